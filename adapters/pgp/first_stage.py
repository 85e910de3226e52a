"""PGP as a named first stage (``--adapter pgp``; :class:`trnet.FirstStage`).

A first-stage folder holds the port's ``pgp.safetensors`` and ``pgp_config.json`` (:func:`save_pgp`)
and, optionally, ``pgp_adapter.json`` with the adapter's options::

    {"score_source": "cluster_size", "seed": 0, "max_agents": 64, "history_s": 3.0}

``history_s`` is how much past each window keeps (3 s by default: PGP's 2 s plus the two keyframes
its motion states look back to); the future is PGP's 6 s. Windows are cut at the scenes' own rate;
the builder samples them at PGP's 2 Hz.

Reading rates. The CLI (``trnet eval --adapter pgp --data scenarionet:DIR``) reads scenes at their
source rate with the window size of ``weights.json`` (``past``, ``future``, in source steps), so
for the ScenarioNet nuScenes files (10 Hz, interpolated from the 2 Hz keyframes at steps 0, 5,
10, ...) a weights folder says ``"past": 31, "future": 64``: windows of 95 steps start at
multiples of 5, so every window's present (step 30 of the window) is a keyframe, and the batcher
keeps 3 s of past and 6 s of future around it. Read at ``rate_hz=2`` with ``past=7, future=12,
stride=19`` the reader cuts the same windows (up to targets whose track ends between keyframes).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from trnet.adapter import FirstStage
from trnet.data.batch import collate
from trnet.data.scene import Scene
from trnet.io.checkpoint import atomic_write_text

from .adapter import PGPAdapter
from .checkpoint import load_pgp, save_pgp
from .inputs import PGPInputConfig
from .model import PGP

ADAPTER_JSON = "pgp_adapter.json"
ADAPTER_KEYS = ("score_source", "seed", "max_agents", "history_s", "official_clustering",
                "chunk_size", "with_loss", "mode_order")


def window_steps(dt: float, history_s: float, future_s: float) -> tuple[int, int]:
    """``(past, future)`` steps of a window at step ``dt`` (``past`` includes the present)."""
    return round(history_s / dt) + 1, round(future_s / dt)


def make_batcher(history_s: float = 3.0, future_s: float = 6.0, max_agents: int | None = 64):
    """``scenes -> Batch``: windows of ``history_s`` / ``future_s`` at the scenes' own rate."""
    def make_batch(scenes: Sequence[Scene]) -> Any:
        dts = {round(s.dt, 6) for s in scenes}
        if len(dts) != 1:
            raise ValueError(f"PGP batch: expected scenes at one rate, got steps {sorted(dts)} s")
        past, future = window_steps(scenes[0].dt, history_s, future_s)
        return collate(scenes, past, future, max_agents=max_agents)
    return make_batch


def save_first_stage(model: PGP, directory: str | Path, **options: Any) -> Path:
    """Write the port and the adapter options (keys: see :data:`ADAPTER_KEYS`)."""
    bad = sorted(set(options) - set(ADAPTER_KEYS))
    if bad:
        raise ValueError(f"save_first_stage: unknown options {bad} (expected {ADAPTER_KEYS})")
    directory = save_pgp(model, directory)
    atomic_write_text(Path(directory) / ADAPTER_JSON, json.dumps(options, indent=2) + "\n")
    return Path(directory)


def load_first_stage(directory: str | Path) -> FirstStage:
    """The :class:`trnet.FirstStage` of a folder written by :func:`save_first_stage`."""
    directory = Path(directory)
    opts: dict[str, Any] = {}
    if (directory / ADAPTER_JSON).is_file():
        opts = json.loads((directory / ADAPTER_JSON).read_text())
        bad = sorted(set(opts) - set(ADAPTER_KEYS))
        if bad:
            raise ValueError(f"{directory / ADAPTER_JSON}: unknown keys {bad} (expected a subset "
                             f"of {ADAPTER_KEYS})")
    cfg = PGPInputConfig()
    adapter = PGPAdapter(score_source=opts.get("score_source", "cluster_size"),
                         input_config=cfg, seed=opts.get("seed"),
                         official_clustering=opts.get("official_clustering", "replace"),
                         chunk_size=opts.get("chunk_size", 64),
                         with_loss=opts.get("with_loss", True),
                         # folders written before mode_order existed were trained on the
                         # k-means label order
                         mode_order=opts.get("mode_order", "cluster"))
    batcher = make_batcher(opts.get("history_s", 3.0), cfg.future_s, opts.get("max_agents", 64))
    return FirstStage(load_pgp(directory), adapter, batcher)
