"""A compact, single-file scene set: the form in which trnet bundles real scenes (the demo's
Argoverse 1 held-out sequences), about 17 KB per AV1 sequence with its navigation-map crop.

One safetensors file, no pickle. Each scene is stored relative to an *origin*, the first
target's position at the current step (its nearest observed one where that is missing; float64),
and only its observed steps carry values:

============================  ===============  =================================================
name                          shape / dtype    meaning
============================  ===============  =================================================
``origin``                    ``[S,2]`` f64    per scene, the frame origin added back on load
``num_agents``, ``num_steps`` ``[S]`` int32    ``A_i``, ``T_i``
``current_index``, ``dt``     ``[S]`` i32/f32  :class:`~trnet.data.scene.Scene` fields
``step_offset``               ``[S+1]`` int64  scene ``i`` owns rows ``[o_i, o_{i+1})`` of
                                               ``valid`` (``A_i*T_i``, agent-major)
``valid_bits``                ``[ceil(R/8)]``  observed or not, one bit per (agent, step) row
                              uint8            (``numpy.packbits``, big-endian bit order)
``observed_offset``           ``[S+1]`` int64  scene ``i`` owns rows ``[v_i, v_{i+1})`` below
``positions``                 ``[V,2]`` f32    observed positions minus the origin
``headings``                  ``[V]`` f32      observed headings, radians
``target_offset``             ``[S+1]`` int64  slices of ``target_indices``
``target_indices``            ``[K]`` int32
``polyline_offset``           ``[S+1]`` int64  scene ``i`` owns polylines ``[q_i, q_{i+1})``
``point_offset``              ``[Q+1]`` int64  polyline ``j`` owns points ``[p_j, p_{j+1})``
``map_points``                ``[P,2]`` f32    map vertices minus the origin
``map_types``                 ``[Q]`` int16    :mod:`trnet.point_types` codes
============================  ===============  =================================================

The strings (scene and agent ids, agent types, city, meta) are one JSON document, zlib-compressed
and base64-encoded, in the file's metadata (``scenes_zlib``), beside ``format``, ``version``,
``attribution`` and the content hash of :mod:`trnet.io.tensorfile`, checked on load.

**Precision** (stated, tested): positions and map points are float32 offsets from a float64
origin, so they come back within float32 rounding of the offset (about 1e-5 m at 100 m).
That is what batching does anyway: :func:`trnet.data.batch.collate` recentres in float64 and
casts to float32, and a HiVT-64 first stage gives bit-identical proposals on a bundled AV1
scene and on its source file. (Rounding to 1 cm, or even 0.1 mm, does not: HiVT's frames come
from the last displacement, which for slow agents is millimetres, so it moved per-target minFDE6
by 15 cm and 1 cm on average.) Unobserved steps come back as 0 (position and heading), as the
readers leave them.
"""

from __future__ import annotations

import base64
import json
import zlib
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import safetensors.numpy as stn

from trnet.data.scene import Scene, SkipReport
from trnet.errors import DataError, reading
from trnet.io import tensorfile
from trnet.io.atomic import atomic_write_bytes

FORMAT = "trnet-compact-scenes"
VERSION = 2


def _offsets(xy: np.ndarray, origin: np.ndarray, scene_id: str, what: str) -> np.ndarray:
    """``xy - origin`` as float32, refusing non-finite values (naming the scene)."""
    rel = (np.asarray(xy, dtype=np.float64).reshape(-1, 2) - origin).astype(np.float32)
    if not np.isfinite(rel).all():
        raise ValueError(f"save_compact: scene {scene_id!r} {what}: expected finite coordinates, "
                         f"got NaN or inf")
    return rel


def _origin(s: Scene, valid: np.ndarray) -> np.ndarray:
    """The first target's position at the current step; where that is unobserved, its nearest
    observed one, else the mean of every observed position (else 0)."""
    n = int(s.target_indices[0])
    seen = np.flatnonzero(valid[n])
    if seen.size:
        t = int(seen[np.abs(seen - s.current_index).argmin()])
        return np.asarray(s.positions[n, t], np.float64)
    if valid.any():
        return np.asarray(s.positions[valid], np.float64).mean(0)
    return np.zeros(2)


def save_compact(scenes: Sequence[Scene], path: str | Path, attribution: str = "",
                 drop_meta: Sequence[str] = ()) -> Path:
    """Write ``scenes`` to one compact file (atomic); ``drop_meta`` names meta keys to leave out
    (bulky per-step extras such as AV1's ``timestamps``). Returns the path."""
    if not scenes:
        raise ValueError("save_compact: expected at least one scene, got none")
    cols: dict[str, list] = {k: [] for k in ("origin", "num_agents", "num_steps", "current_index",
                                             "dt", "positions", "headings", "valid",
                                             "target_indices", "map_points", "map_types")}
    step_off, obs_off, tgt_off, poly_off, pt_off = [0], [0], [0], [0], [0]
    strings = []
    for s in scenes:
        if len(s.target_indices) == 0:
            raise ValueError(f"save_compact: scene {s.scene_id!r} target_indices: expected at "
                             f"least one target, got none")
        valid = np.asarray(s.valid, bool)
        origin = _origin(s, valid)
        cols["origin"].append(origin)
        cols["num_agents"].append(s.num_agents)
        cols["num_steps"].append(s.num_steps)
        cols["current_index"].append(s.current_index)
        cols["dt"].append(s.dt)
        cols["positions"].append(_offsets(np.asarray(s.positions)[valid], origin, s.scene_id,
                                          "positions"))
        cols["headings"].append(np.asarray(s.headings, np.float32)[valid])
        cols["valid"].append(valid.astype(np.uint8).reshape(-1))
        step_off.append(step_off[-1] + s.num_agents * s.num_steps)
        obs_off.append(obs_off[-1] + int(valid.sum()))
        cols["target_indices"].append(np.asarray(s.target_indices, np.int32))
        tgt_off.append(tgt_off[-1] + len(s.target_indices))
        for line in s.map_polylines:
            cols["map_points"].append(_offsets(line, origin, s.scene_id, "map_polylines"))
            pt_off.append(pt_off[-1] + len(line))
        cols["map_types"].append(np.asarray(s.map_types, np.int16))
        poly_off.append(poly_off[-1] + len(s.map_polylines))
        strings.append({"scene_id": s.scene_id, "agent_ids": list(s.agent_ids),
                        "agent_types": list(s.agent_types), "city": s.city,
                        "meta": {k: v for k, v in s.meta.items() if k not in drop_meta}})
    arrays = {
        "origin": np.stack(cols["origin"]),
        "num_agents": np.asarray(cols["num_agents"], np.int32),
        "num_steps": np.asarray(cols["num_steps"], np.int32),
        "current_index": np.asarray(cols["current_index"], np.int32),
        "dt": np.asarray(cols["dt"], np.float32),
        "step_offset": np.asarray(step_off, np.int64),
        "valid_bits": np.packbits(np.concatenate(cols["valid"])),
        "observed_offset": np.asarray(obs_off, np.int64),
        "positions": np.concatenate(cols["positions"]).reshape(-1, 2),
        "headings": np.concatenate(cols["headings"]),
        "target_offset": np.asarray(tgt_off, np.int64),
        "target_indices": np.concatenate(cols["target_indices"]),
        "polyline_offset": np.asarray(poly_off, np.int64),
        "point_offset": np.asarray(pt_off, np.int64),
        "map_points": (np.concatenate(cols["map_points"]) if cols["map_points"]
                       else np.zeros((0, 2), np.float32)),
        "map_types": np.concatenate(cols["map_types"]),
    }
    text = json.dumps(strings, separators=(",", ":"), allow_nan=False).encode("utf-8")
    meta = {"format": FORMAT, "version": str(VERSION), "attribution": attribution,
            "scenes_zlib": base64.b64encode(zlib.compress(text, 9)).decode("ascii")}
    return atomic_write_bytes(path, tensorfile.dump(stn.save(arrays), meta))


def load_compact(path: str | Path) -> tuple[list[Scene], SkipReport]:
    """Read a :func:`save_compact` file back into scenes in their source frame (float64
    positions and map points, float32 headings). Raises :class:`~trnet.errors.DataError` naming
    the file when it is not one, or its content hash does not match."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: compact scene file not found")
    with reading(path, "a trnet compact scene file", content=True):
        raw = path.read_bytes()
        meta = tensorfile.parse(raw, str(path)).metadata
        if meta.get("format") != FORMAT:
            raise DataError(f"{path}: expected format {FORMAT!r}, got {meta.get('format')!r}",
                            path=path, reason="format_error")
        if meta.get("version") != str(VERSION):
            raise DataError(f"{path}: expected version {VERSION}, got {meta.get('version')!r}",
                            path=path, reason="format_error")
        a = stn.load(raw)
        a["valid"] = np.unpackbits(a["valid_bits"], count=int(a["step_offset"][-1]))
        strings = json.loads(zlib.decompress(base64.b64decode(meta["scenes_zlib"])))
        scenes = [_scene(a, i, strings[i]) for i in range(len(strings))]
    report = SkipReport()
    report.kept = len(scenes)
    return scenes, report


def _scene(a: dict, i: int, strings: dict) -> Scene:
    n, t = int(a["num_agents"][i]), int(a["num_steps"][i])
    o = a["origin"][i]
    rows = slice(int(a["step_offset"][i]), int(a["step_offset"][i + 1]))
    obs = slice(int(a["observed_offset"][i]), int(a["observed_offset"][i + 1]))
    valid = a["valid"][rows].reshape(n, t).astype(bool)
    pos = np.zeros((n, t, 2))
    pos[valid] = a["positions"][obs].astype(np.float64) + o
    heads = np.zeros((n, t), np.float32)
    heads[valid] = a["headings"][obs]
    q0, q1 = int(a["polyline_offset"][i]), int(a["polyline_offset"][i + 1])
    po = a["point_offset"]
    lines = [a["map_points"][int(po[j]):int(po[j + 1])].astype(np.float64) + o
             for j in range(q0, q1)]
    tg = slice(int(a["target_offset"][i]), int(a["target_offset"][i + 1]))
    return Scene(scene_id=strings["scene_id"], positions=pos, headings=heads,
                 valid=valid, agent_ids=list(strings["agent_ids"]),
                 agent_types=list(strings["agent_types"]),
                 target_indices=a["target_indices"][tg].astype(np.int64),
                 current_index=int(a["current_index"][i]), dt=float(a["dt"][i]),
                 map_polylines=lines, map_types=a["map_types"][q0:q1].astype(np.int64),
                 city=strings["city"], meta=dict(strings["meta"]))
