"""Head-only checkpoints, in the style of PEFT's ``save_pretrained``: TRNet's weights in
``trnet.safetensors`` plus ``trnet_config.json``. No pickle anywhere.

One source of truth: the weights file carries, in its (sorted) metadata, the config it was
trained with, a content hash of its tensors (:mod:`trnet.tensorfile`) and, when given, the
provenance of the proposals it was trained on. ``trnet_config.json`` is the readable copy of that
config. Loading checks the hash and compares the two configs field by field; any difference is
refused with an error naming the fields, so a hand-edited JSON, or a new JSON beside old weights
(an interrupted save), never loads. The weights are written first, then the JSON, each
atomically (:mod:`trnet.atomic`): after a crash between the two, the pair loads only if both
configs agree, i.e. only if it is consistent.

Heads saved before the content hash existed (the committed demo, HiVT and PGP heads) load
*unchecked*: :func:`read_head` reports ``checked=False``. A hash that is present must match.

This module knows nothing of :class:`~trnet.TRNet`: it reads and writes configs and tensors;
``TRNet.from_pretrained`` builds the module.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import safetensors.torch as st
import torch
from safetensors import SafetensorError, safe_open
from torch import nn

from trnet._version import __version__
from trnet.config import TRNetConfig
from trnet.errors import CheckpointError
from trnet.io import tensorfile
from trnet.io.atomic import atomic_write, atomic_write_bytes, atomic_write_text

WEIGHTS_NAME = "trnet.safetensors"
CONFIG_NAME = "trnet_config.json"
FORMAT = "trnet-head"
PROVENANCE_KEY = "provenance"

__all__ = ["CONFIG_NAME", "FORMAT", "WEIGHTS_NAME", "HeadFiles", "atomic_write",
           "atomic_write_text", "load_strict", "load_tensors", "read_head", "read_metadata",
           "save_head", "save_tensors"]


def save_tensors(path: str | Path, tensors: Mapping[str, torch.Tensor],
                 metadata: Mapping[str, str] | None = None) -> Path:
    """Atomic safetensors write (tensors made contiguous, detached, on the CPU), with sorted
    metadata and a content hash: the same tensors and metadata always give the same bytes."""
    clean = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    return atomic_write_bytes(path, tensorfile.dump(st.save(clean), dict(metadata or {})))


def load_tensors(path: str | Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Read a safetensors file, checking its content hash when it has one."""
    return _load(path, device)[0]


def _load(path: str | Path, device: str = "cpu") -> tuple[dict[str, torch.Tensor],
                                                          tensorfile.Parsed]:
    path = Path(path)
    raw = tensorfile.read_bytes(path)
    try:
        tensors = st.load(raw)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or "
                              f"corrupt?): {e}", path=path, reason="truncated") from None
    parsed = tensorfile.parse(raw, str(path))
    if device != "cpu":
        tensors = {k: v.to(device) for k, v in tensors.items()}
    return tensors, parsed


def read_metadata(path: str | Path) -> dict[str, str]:
    """A safetensors file's metadata (without reading its tensors)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError) as e:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or "
                              f"corrupt?): {e}", path=path, reason="truncated") from None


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
        raise CheckpointError(f"{source}: weights do not match {type(module).__name__}: "
                              + "; ".join(parts), path=source, reason="mismatch")
    module.load_state_dict(state, strict=True)


# --- heads -----------------------------------------------------------------------------------
def save_head(model: nn.Module, directory: str | Path,
              provenance: Mapping[str, Any] | None = None) -> Path:
    """Write a TRNet head (any module with a ``config: TRNetConfig``) to ``directory``.

    ``provenance`` (JSON-serialisable) records what the head was trained on, e.g. the proposal
    cache's :attr:`~trnet.cache.ProposalCache.provenance`; :mod:`trnet.provenance` compares it
    with the cache a head is evaluated on. Returns the directory.
    """
    directory = Path(directory)
    cfg = model.config  # type: ignore[attr-defined]
    meta = {"format": FORMAT, "trnet_version": __version__,
            "config": json.dumps(cfg.to_dict(), sort_keys=True)}
    if provenance is not None:
        meta[PROVENANCE_KEY] = json.dumps(provenance, sort_keys=True)
    save_tensors(directory / WEIGHTS_NAME, model.state_dict(), metadata=meta)
    atomic_write_text(directory / CONFIG_NAME, cfg.to_json() + "\n")
    return directory


@dataclass(frozen=True)
class HeadFiles:
    """What :func:`read_head` found: the config, the tensors, the weights' metadata, whether a
    content hash was checked (``False``: a legacy head, unchecked) and the provenance."""

    config: TRNetConfig
    state: dict[str, torch.Tensor]
    metadata: dict[str, str]
    checked: bool
    provenance: dict[str, Any] | None


def _config_diff(a: TRNetConfig, b: TRNetConfig) -> list[str]:
    da, db = a.to_dict(), b.to_dict()
    return [f"{k}: {da[k]!r} in {CONFIG_NAME}, {db[k]!r} in {WEIGHTS_NAME}"
            for k in sorted(da) if da[k] != db[k]]


def read_head(directory: str | Path, map_location: str = "cpu") -> HeadFiles:
    """Read and check a head folder written by :func:`save_head`.

    Raises ``FileNotFoundError`` for a missing folder or file, and
    :class:`~trnet.errors.CheckpointError` for a truncated file, a content hash that does not
    match, or a ``trnet_config.json`` that disagrees with the config in the weights' metadata
    (naming every differing field).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory holding {CONFIG_NAME} and "
                                f"{WEIGHTS_NAME}")
    cfg = TRNetConfig.load(directory / CONFIG_NAME)
    weights = directory / WEIGHTS_NAME
    state, parsed = _load(weights, map_location)
    meta = parsed.metadata
    if "config" in meta:
        try:
            stored = TRNetConfig.from_dict(json.loads(meta["config"]), source=f"{weights} "
                                           f"metadata 'config'")
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{weights}: metadata 'config': expected JSON, got {e}",
                                  path=weights, reason="corrupt") from None
        diff = _config_diff(cfg, stored)
        if diff:
            raise CheckpointError(
                f"{directory}: {CONFIG_NAME} disagrees with the config the weights were saved "
                f"with, on {len(diff)} field(s): " + "; ".join(diff) + f". The weights' own "
                f"config is the truth: restore {CONFIG_NAME} (or re-save the head; an "
                f"interrupted save leaves this too)", path=directory, reason="config_mismatch")
    prov = meta.get(PROVENANCE_KEY)
    return HeadFiles(cfg, state, meta, parsed.checked,
                     json.loads(prov) if prov is not None else None)

