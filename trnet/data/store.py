"""An on-disk scene dataset that is not pickle: safetensors shards plus a JSON index.

Layout of a dataset folder::

    index.json                 format, version, shard names, and per scene its strings and
                               scalars (scene_id, agent_ids, agent_types, current_index, dt,
                               city, meta) with the shard and row that hold its arrays
    shard-00000.safetensors    the arrays of up to ``scenes_per_shard`` scenes, concatenated
    shard-00001.safetensors    ...

Arrays in a shard (``S`` scenes; ``A_i`` agents and ``T_i`` steps in scene ``i``):

============================  ===============  =================================================
name                          shape / dtype    meaning
============================  ===============  =================================================
``num_agents``, ``num_steps`` ``[S]`` int64    ``A_i``, ``T_i``
``step_offset``               ``[S+1]`` int64  scene ``i`` owns rows ``[o_i, o_{i+1})`` of the
                                               three arrays below, ``A_i*T_i`` rows, agent-major
``positions``                 ``[R,2]`` f32    ``Scene.positions`` flattened
``headings``                  ``[R]`` f32      ``Scene.headings`` flattened
``valid``                     ``[R]`` bool     ``Scene.valid`` flattened
``target_offset``             ``[S+1]`` int64  slices of ``target_indices``
``target_indices``            ``[K]`` int64    ``Scene.target_indices`` concatenated
``polyline_offset``           ``[S+1]`` int64  scene ``i`` owns polylines ``[q_i, q_{i+1})``
``point_offset``              ``[Q+1]`` int64  polyline ``j`` owns points ``[p_j, p_{j+1})``
``map_points``                ``[P,2]`` f32    every polyline vertex
``map_types``                 ``[Q]`` int64    ``Scene.map_types`` concatenated
============================  ===============  =================================================

Arrays are stored in the :class:`~trnet.data.scene.Scene` contract dtypes, so a round trip is
bit-exact for scenes that follow the contract. ``meta`` must survive ``json`` unchanged (no
tuples, numpy scalars or NaN); saving checks it. Every file is written to a temporary name and
moved into place; ``index.json`` is written last, so a folder with an index is complete.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from trnet.checkpoint import atomic_write
from trnet.data.scene import Scene, SkipReport

FORMAT = "trnet-scenes"
VERSION = 1
INDEX = "index.json"


def _check_meta(scene: Scene) -> None:
    try:
        back = json.loads(json.dumps(scene.meta, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"save_scenes: scene {scene.scene_id!r} meta: expected JSON-serialisable "
                         f"values (str, int, float, bool, None, list, dict), got {e}") from e
    if back != scene.meta:
        bad = next((k for k in scene.meta if back.get(k) != scene.meta[k]), "?")
        raise ValueError(f"save_scenes: scene {scene.scene_id!r} meta[{bad!r}]: expected a value "
                         f"that survives JSON unchanged (lists, not tuples), got "
                         f"{type(scene.meta.get(bad)).__name__}")


def _shard_arrays(scenes: list[Scene]) -> dict[str, np.ndarray]:
    A = np.array([s.num_agents for s in scenes], np.int64)
    T = np.array([s.num_steps for s in scenes], np.int64)
    K = np.array([len(s.target_indices) for s in scenes], np.int64)
    Q = np.array([len(s.map_polylines) for s in scenes], np.int64)
    polys = [np.asarray(p, np.float32).reshape(-1, 2) for s in scenes for p in s.map_polylines]
    P = np.array([len(p) for p in polys], np.int64)

    def offsets(n: np.ndarray) -> np.ndarray:
        return np.concatenate([[0], np.cumsum(n)]).astype(np.int64)

    def cat(parts: list[np.ndarray], shape: tuple[int, ...], dtype) -> np.ndarray:  # type: ignore[no-untyped-def]
        return (np.ascontiguousarray(np.concatenate(parts).astype(dtype, copy=False))
                if parts else np.zeros(shape, dtype))

    return {
        "num_agents": A, "num_steps": T, "step_offset": offsets(A * T),
        "positions": cat([np.asarray(s.positions, np.float32).reshape(-1, 2) for s in scenes],
                         (0, 2), np.float32),
        "headings": cat([np.asarray(s.headings, np.float32).reshape(-1) for s in scenes], (0,),
                        np.float32),
        "valid": cat([np.asarray(s.valid, bool).reshape(-1) for s in scenes], (0,), bool),
        "target_offset": offsets(K),
        "target_indices": cat([np.asarray(s.target_indices, np.int64).reshape(-1)
                               for s in scenes], (0,), np.int64),
        "polyline_offset": offsets(Q),
        "point_offset": offsets(P),
        "map_points": cat(polys, (0, 2), np.float32),
        "map_types": cat([np.asarray(s.map_types, np.int64).reshape(-1) for s in scenes], (0,),
                         np.int64),
    }


def save_scenes(scenes: list[Scene], directory: str | os.PathLike, scenes_per_shard: int = 1000,
                overwrite: bool = False) -> Path:
    """Write ``scenes`` to ``directory`` (created if needed). Returns the index path."""
    d = Path(directory)
    if scenes_per_shard < 1:
        raise ValueError(f"save_scenes(scenes_per_shard): expected >= 1, got {scenes_per_shard}")
    if (d / INDEX).exists() and not overwrite:
        raise FileExistsError(f"save_scenes: {d / INDEX} exists; pass overwrite=True to replace "
                              f"the dataset")
    d.mkdir(parents=True, exist_ok=True)
    for s in scenes:
        _check_meta(s)
        if s.positions.ndim != 3 or s.valid.shape != s.positions.shape[:2] \
                or s.headings.shape != s.positions.shape[:2]:
            raise ValueError(f"save_scenes: scene {s.scene_id!r}: expected positions [A,T,2] and "
                             f"headings/valid [A,T], got {list(s.positions.shape)}, "
                             f"{list(s.headings.shape)}, {list(s.valid.shape)}")
        if len(s.agent_ids) != s.num_agents or len(s.agent_types) != s.num_agents:
            raise ValueError(f"save_scenes: scene {s.scene_id!r}: expected {s.num_agents} "
                             f"agent_ids and agent_types, got {len(s.agent_ids)} and "
                             f"{len(s.agent_types)}")
    shards, entries = [], []
    for k, start in enumerate(range(0, len(scenes), scenes_per_shard)):
        chunk = list(scenes[start:start + scenes_per_shard])
        name = f"shard-{k:05d}.safetensors"
        arrays = _shard_arrays(chunk)
        atomic_write(d / name, lambda tmp, a=arrays: save_file(a, tmp, metadata={
            "format": FORMAT, "version": str(VERSION)}))
        shards.append(name)
        for row, s in enumerate(chunk):
            entries.append({"scene_id": s.scene_id, "shard": k, "row": row,
                            "agent_ids": [str(a) for a in s.agent_ids],
                            "agent_types": [str(t) for t in s.agent_types],
                            "current_index": int(s.current_index), "dt": float(s.dt),
                            "city": s.city, "meta": s.meta})
    index = {"format": FORMAT, "version": VERSION, "num_scenes": len(scenes), "shards": shards,
             "scenes": entries}
    text = json.dumps(index, allow_nan=False)
    atomic_write(d / INDEX, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))
    return d / INDEX


def load_scenes_dir(directory: str | os.PathLike) -> tuple[list[Scene], SkipReport]:
    """Read a dataset written by :func:`save_scenes`.

    Returns ``(scenes, report)`` like every reader; nothing is ever skipped here, so the report
    only counts the scenes (``report.kept``).
    """
    d = Path(directory)
    path = d / INDEX
    if not path.is_file():
        raise FileNotFoundError(f"load_scenes_dir: expected {path} (a folder written by "
                                f"trnet.data.store.save_scenes)")
    index = json.loads(path.read_text(encoding="utf-8"))
    if index.get("format") != FORMAT or index.get("version") != VERSION:
        raise ValueError(f"load_scenes_dir {path}: expected format {FORMAT!r} version {VERSION}, "
                         f"got {index.get('format')!r} version {index.get('version')!r}")
    arrays = [load_file(str(d / name)) for name in index["shards"]]
    out = []
    for e in index["scenes"]:
        a = arrays[e["shard"]]
        r = e["row"]
        A, T = int(a["num_agents"][r]), int(a["num_steps"][r])
        s0, s1 = a["step_offset"][r], a["step_offset"][r + 1]
        t0, t1 = a["target_offset"][r], a["target_offset"][r + 1]
        q0, q1 = a["polyline_offset"][r], a["polyline_offset"][r + 1]
        po = a["point_offset"]
        out.append(Scene(
            scene_id=e["scene_id"],
            positions=a["positions"][s0:s1].reshape(A, T, 2).copy(),
            headings=a["headings"][s0:s1].reshape(A, T).copy(),
            valid=a["valid"][s0:s1].reshape(A, T).copy(),
            agent_ids=list(e["agent_ids"]),
            agent_types=list(e["agent_types"]),
            target_indices=a["target_indices"][t0:t1].copy(),
            current_index=int(e["current_index"]),
            dt=float(e["dt"]),
            map_polylines=[a["map_points"][po[j]:po[j + 1]].copy() for j in range(q0, q1)],
            map_types=a["map_types"][q0:q1].copy(),
            city=e["city"],
            meta=e["meta"],
        ))
    if len(out) != index.get("num_scenes", len(out)):
        raise ValueError(f"load_scenes_dir {path}: expected {index['num_scenes']} scenes, found "
                         f"{len(out)}")
    return out, SkipReport(kept=len(out))
