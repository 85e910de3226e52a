"""Frozen-proposal caches: run a first stage once, fine-tune heads many times.

Layout of a cache folder::

    index.json              sizes, shard list, scene ids, the first stage that made it
    shard-00000.safetensors ragged per-scene tensors, concatenated:
        trajectories [sum N, M, F, 2]   scores [sum N, M]   features [sum N, M, D]
        origins [sum N, 2]   headings [sum N]   target [sum N] (uint8)
        future [sum N, F, 2]   future_mask [sum N, F] (uint8)
        points [sum L, 2]   point_types [sum L]
        agent_offsets [S+1]   point_offsets [S+1]   (int64, per scene of the shard)

Everything is in the batch frame of :mod:`trnet.data.batch` (each scene translated by its first
target's current position). Reading uses ``safe_open``: tensors are memory-mapped and only the
slices of the requested scenes are materialised.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from torch import Tensor

from trnet.checkpoint import atomic_write_text, save_tensors
from trnet.types import Proposals, SceneContext

INDEX = "index.json"
FORMAT = "trnet-proposal-cache-v1"


@dataclass(frozen=True)
class CachedBatch:
    """One training batch read from a cache."""

    proposals: Proposals
    scene: SceneContext
    future: Tensor  # [B,N,F,2]
    future_mask: Tensor  # [B,N,F]
    scene_ids: list[str]


def write_cache(batches: Iterable[tuple[Proposals, SceneContext, Tensor, Tensor, list[str]]],
                directory: str | Path, meta: dict[str, Any] | None = None,
                scenes_per_shard: int = 512) -> Path:
    """Write ``(proposals, scene, future, future_mask, scene_ids)`` batches to ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    shards: list[dict] = []
    ids: list[str] = []
    buf: dict[str, list[Tensor]] = {}
    counts: list[tuple[int, int]] = []
    sizes: dict[str, int] = {}

    def flush() -> None:
        if not counts:
            return
        agents = torch.tensor([0] + [c[0] for c in counts]).cumsum(0)
        points = torch.tensor([0] + [c[1] for c in counts]).cumsum(0)
        tensors = {k: torch.cat(v) for k, v in buf.items()}
        tensors["agent_offsets"], tensors["point_offsets"] = agents, points
        name = f"shard-{len(shards):05d}.safetensors"
        save_tensors(directory / name, tensors, metadata={"format": FORMAT})
        shards.append({"file": name, "scenes": len(counts)})
        buf.clear()
        counts.clear()

    for proposals, scene, future, future_mask, scene_ids in batches:
        p = proposals.detach().to("cpu")
        sizes = {"num_modes": p.num_modes, "horizon": p.horizon, "feature_dim": p.feature_dim}
        for b in range(p.batch_size):
            am = p.agent_mask[b]
            pm = scene.point_mask[b].cpu()
            parts = {
                "trajectories": p.trajectories[b, am], "scores": p.scores[b, am],
                "features": p.features[b, am], "origins": p.origins[b, am],
                "headings": p.headings[b, am], "target": p.target_mask[b, am].to(torch.uint8),
                "future": future[b].cpu()[am], "future_mask": future_mask[b].cpu()[am].to(
                    torch.uint8),
                "points": scene.points[b].cpu()[pm], "point_types": scene.point_types[b].cpu()[pm],
            }
            for k, v in parts.items():
                buf.setdefault(k, []).append(v.contiguous())
            counts.append((int(am.sum()), int(pm.sum())))
            ids.append(scene_ids[b])
            if len(counts) >= scenes_per_shard:
                flush()
    flush()
    index = {"format": FORMAT, **sizes, "num_scenes": len(ids), "shards": shards,
             "scene_ids": ids, "meta": meta or {}}
    atomic_write_text(directory / INDEX, json.dumps(index, indent=1) + "\n")
    return directory


class ProposalCache:
    """Lazy, memory-mapped reader of a cache folder. ``len(cache)`` scenes; ``cache[i]`` gives
    one scene's tensors; :meth:`batches` yields :class:`CachedBatch` objects."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        path = self.directory / INDEX
        if not path.is_file():
            raise FileNotFoundError(f"{path}: not a trnet proposal cache (no {INDEX}); write one "
                                    "with `trnet cache`")
        self.index = json.loads(path.read_text())
        if self.index.get("format") != FORMAT:
            raise ValueError(f"{path}: expected format {FORMAT!r}, got "
                             f"{self.index.get('format')!r}")
        self._handles: dict[int, Any] = {}
        self._offsets: dict[int, tuple[Tensor, Tensor]] = {}
        self._where: list[tuple[int, int]] = []
        for s, shard in enumerate(self.index["shards"]):
            self._where += [(s, i) for i in range(shard["scenes"])]

    @property
    def meta(self) -> dict[str, Any]:
        return self.index.get("meta", {})

    @property
    def scene_ids(self) -> list[str]:
        return list(self.index["scene_ids"])

    def __len__(self) -> int:
        return len(self._where)

    def _shard(self, s: int):  # type: ignore[no-untyped-def]
        if s not in self._handles:
            f = safe_open(str(self.directory / self.index["shards"][s]["file"]), framework="pt")
            self._handles[s] = f
            self._offsets[s] = (f.get_tensor("agent_offsets"), f.get_tensor("point_offsets"))
        return self._handles[s]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        s, j = self._where[i]
        f = self._shard(s)
        ao, po = self._offsets[s]
        a0, a1, p0, p1 = int(ao[j]), int(ao[j + 1]), int(po[j]), int(po[j + 1])
        out = {}
        for k in ("trajectories", "scores", "features", "origins", "headings", "target", "future",
                  "future_mask"):
            out[k] = f.get_slice(k)[a0:a1]
        out["points"] = f.get_slice("points")[p0:p1]
        out["point_types"] = f.get_slice("point_types")[p0:p1]
        return out

    def collate(self, items: Sequence[dict[str, Tensor]], ids: list[str]) -> CachedBatch:
        p = Proposals.from_list([x["trajectories"] for x in items], [x["scores"] for x in items],
                                [x["features"] for x in items], [x["origins"] for x in items],
                                [x["headings"] for x in items],
                                target_mask=[x["target"].bool() for x in items])
        scene = SceneContext.from_list([x["points"] for x in items],
                                       [x["point_types"] for x in items])
        n = p.num_agents
        fut = torch.zeros(len(items), n, p.horizon, 2)
        fm = torch.zeros(len(items), n, p.horizon, dtype=torch.bool)
        for b, x in enumerate(items):
            fut[b, : x["future"].shape[0]] = x["future"]
            fm[b, : x["future"].shape[0]] = x["future_mask"].bool()
        return CachedBatch(p, scene, fut, fm, ids)

    def batches(self, batch_size: int, indices: Sequence[int] | None = None,
                shuffle: bool = False, generator: torch.Generator | None = None
                ) -> Iterator[CachedBatch]:
        idx = list(range(len(self))) if indices is None else list(indices)
        if shuffle:
            perm = torch.randperm(len(idx), generator=generator).tolist()
            idx = [idx[i] for i in perm]
        ids = self.index["scene_ids"]
        for k in range(0, len(idx), batch_size):
            chunk = idx[k:k + batch_size]
            yield self.collate([self[i] for i in chunk], [ids[i] for i in chunk])


def cache_first_stage(propose: Callable[[Any], tuple[Proposals, SceneContext]],
                      targets: Callable[[Any], tuple[Tensor, Tensor]],
                      batches: Iterable[Any], directory: str | Path,
                      meta: dict[str, Any] | None = None, progress: bool = True) -> Path:
    """Run ``propose(batch)`` (a frozen first stage behind its adapter) over ``batches`` once and
    write the cache."""
    from trnet.progress import progress_bar

    def gen():  # type: ignore[no-untyped-def]
        with torch.no_grad():
            for batch in progress_bar(batches, desc="caching", disable=not progress):
                p, s = propose(batch)
                fut, fm = targets(batch)
                yield p, s, fut, fm, list(batch.scene_ids)

    return write_cache(gen(), directory, meta=meta)
