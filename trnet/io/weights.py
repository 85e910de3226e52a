"""The weights folder (what ``--weights DIR`` means everywhere)::

    DIR/weights.json     {"adapter": "baseline"|"hivt"|"pgp"|..., "past", "future", "map", ...}
    DIR/first_stage/     the first stage's own safetensors + JSON config
    DIR/trnet/           trnet.safetensors + trnet_config.json (TRNet.save_pretrained)
"""

from __future__ import annotations

import json
from pathlib import Path

from trnet.io.atomic import atomic_write_text

WEIGHTS_JSON = "weights.json"


def read_weights_info(directory: str | Path) -> dict:
    path = Path(directory) / WEIGHTS_JSON
    if not path.is_file():
        raise FileNotFoundError(f"{path}: not a trnet weights folder (expected {WEIGHTS_JSON}, "
                                "first_stage/ and trnet/)")
    return json.loads(path.read_text())


def write_weights_info(directory: str | Path, info: dict) -> None:
    atomic_write_text(Path(directory) / WEIGHTS_JSON, json.dumps(info, indent=2) + "\n")


def check_map_requirement(info: dict, map_spec: str | None, weights: str | Path) -> None:
    """A weights folder trained with a map needs that map at evaluation time."""
    need = info.get("map")
    if need and not map_spec:
        raise ValueError(f"{Path(weights) / WEIGHTS_JSON}: these weights were trained with a "
                         f"{need} map; pass --map {need}:MAPDIR (the Python API: map_spec=...)")
    if not need and map_spec:
        raise ValueError(f"{Path(weights) / WEIGHTS_JSON}: these weights were trained without a "
                         f"map; drop --map {map_spec}")
