"""Loading official PGP checkpoints and saving/loading the port without pickle.

* :func:`load_official_checkpoint` reads a checkpoint written by the official trainer
  (``torch.save({'epoch', 'model_state_dict', 'optimizer_state_dict', 'scheduler_state_dict',
  'min_val_metric'})``) with ``torch.load(weights_only=True)``, PyTorch's restricted unpickler
  (tensors, containers and plain numbers only), and loads ``model_state_dict`` strictly; the
  model's ``checkpoint_info`` records the file's name and sha256 (:func:`official_provenance`).
  A state dict of another configuration is refused naming the mis-shaped keys and the config
  fields their shapes imply (:func:`implied_config_fields`).
* :func:`save_pgp` / :func:`load_pgp` store the port as ``pgp.safetensors`` plus
  ``pgp_config.json`` (atomic writes, no pickle).
"""

from __future__ import annotations

import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from trnet.errors import CheckpointError, reading
from trnet.io.atomic import sha256_file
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
    bad = sorted(str(k) for k, v in state.items() if not isinstance(v, torch.Tensor))
    if bad:
        raise CheckpointError(f"{path}: model_state_dict: expected tensors, got other values "
                              f"at {bad[:8]}", path=path)
    if state and all(k.startswith("module.") for k in state):  # saved from DataParallel
        state = {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


# config field <- (state-dict key, dimension); a reading of the official layout's shapes
_IMPLIED: tuple[tuple[str, str, int], ...] = (
    ("encoder.target_agent_feat_size", "encoder.target_agent_emb.weight", 1),
    ("encoder.target_agent_emb_size", "encoder.target_agent_emb.weight", 0),
    ("encoder.target_agent_enc_size", "encoder.target_agent_enc.weight_hh_l0", 1),
    ("encoder.node_feat_size", "encoder.node_emb.weight", 1),
    ("encoder.node_emb_size", "encoder.node_emb.weight", 0),
    ("encoder.node_enc_size", "encoder.node_encoder.weight_hh_l0", 1),
    ("encoder.nbr_emb_size", "encoder.nbr_emb.weight", 0),
    ("encoder.nbr_enc_size", "encoder.nbr_enc.weight_hh_l0", 1),
    ("aggregator.pi_h1_size", "aggregator.pi_h1.weight", 0),
    ("aggregator.pi_h2_size", "aggregator.pi_h2.weight", 0),
    ("aggregator.emb_size", "aggregator.query_emb.weight", 0),
    ("decoder.hidden_size", "decoder.hidden.weight", 0),
)


def implied_config_fields(state: Mapping[str, torch.Tensor]) -> dict[str, int]:
    """The :class:`PGPConfig` fields (``"encoder.node_enc_size"``, ...) that the shapes of an
    official state dict fix, as far as its keys are present."""
    out: dict[str, int] = {}
    for name, key, dim in _IMPLIED:
        t = state.get(key)
        if isinstance(t, torch.Tensor) and t.dim() > dim:
            out[name] = int(t.shape[dim])
    if isinstance(t := state.get("encoder.nbr_emb.weight"), torch.Tensor) and t.dim() == 2:
        out["encoder.nbr_feat_size"] = int(t.shape[1]) - 1  # + PGP's vehicle/pedestrian flag
    if isinstance(t := state.get("decoder.op_traj.weight"), torch.Tensor) and t.dim() == 2:
        out["decoder.op_len"] = int(t.shape[0]) // 2
    gat = {int(m.group(1)) for k in state if (m := re.match(r"encoder\.gat\.(\d+)\.", k))}
    if gat:
        out["encoder.num_gat_layers"] = max(gat) + 1
    return out


def _config_value(config: PGPConfig, name: str) -> Any:
    group, field = name.split(".")
    return getattr(getattr(config, group), field)


def check_official_shapes(state: Mapping[str, torch.Tensor], config: PGPConfig,
                          source: str) -> None:
    """Refuse a state dict of another PGP configuration: one error naming every mis-shaped key
    and the config fields (expected = ``config``'s, got = the shapes') they imply."""
    own = PGP(config).state_dict()
    shapes = sorted(f"{k}: expected {list(own[k].shape)}, got {list(state[k].shape)}"
                    for k in set(own) & set(state)
                    if isinstance(state[k], torch.Tensor) and own[k].shape != state[k].shape)
    fields = sorted(f"{name}: expected {_config_value(config, name)}, got {value}"
                    for name, value in implied_config_fields(state).items()
                    if value != _config_value(config, name))
    if not shapes and not fields:
        return
    msg = f"{source}: an official PGP checkpoint of another configuration than the port's"
    if shapes:
        msg += f"; mis-shaped keys {shapes}"
    if fields:
        msg += f"; the shapes imply the config fields {fields}"
    raise CheckpointError(msg + " (pass config=PGPConfig(...) matching the checkpoint's YAML)",
                          path=source, reason="mismatch")


def official_provenance(path: str | Path) -> dict[str, str]:
    """``{"file": NAME, "sha256": HEX}`` of an official checkpoint file."""
    path = Path(path)
    return {"file": path.name, "sha256": sha256_file(path)}


def load_official_checkpoint(path: str | Path, config: PGPConfig | None = None,
                             map_location: str | torch.device = "cpu") -> PGP:
    """Build the port and load an official checkpoint's weights strictly (all 77 keys,
    including the buffer ``aggregator.pos_enc.inv_freq``). The model's ``checkpoint_info`` holds
    ``{"path", "file", "sha256"}`` of the file read."""
    model = PGP(config)
    state = read_official_state_dict(path, map_location)
    check_official_shapes(state, model.config, str(path))
    load_strict(model, state, str(path))
    model.checkpoint_info = {"path": str(path), **official_provenance(path)}  # type: ignore[assignment]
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
